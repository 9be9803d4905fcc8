"""Executing the numbered notebooks (what ``make figures`` and the test suite do)."""
from __future__ import annotations

import html
import os
import re
from pathlib import Path

PRESETS = ("quick", "teach", "paper")


def notebook_paths(root: str | os.PathLike = ".") -> list[Path]:
    """The numbered notebooks under ``<root>/notebooks``, in order."""
    return sorted(Path(root, "notebooks").glob("[0-9][0-9]*.ipynb"))


_TQDM_STATS = re.compile(r"(\d+(?:\.\d+)?[kM]?/\d+(?:\.\d+)?[kM]?\s*\[[^\]]*\])")


def inner_progress_text(msg: dict, previous: str = "") -> tuple[str | None, str]:
    """What a kernel message says about a progress bar running inside a cell, as one short line.

    tqdm in a kernel (``tqdm.auto``) is a widget: each refresh sends the left text (``desc: 45%``)
    and then the right text (``83/184 [00:10<00:12, 8.1it/s]``) as widget updates; tqdm on a plain
    stream writes carriage-return-separated lines to stderr; transformers' ``Trainer`` displays an
    HTML ``<progress>`` bar labelled ``[ 45/184 00:10 < 00:12, 3.9 it/s, Epoch 0.7/3]``.

    Returns ``(line or None, previous)``, where ``previous`` is the last widget text seen (the left
    text that belongs to the next right text).
    """
    content = msg.get("content", {})
    kind = msg.get("msg_type", "")
    if kind == "stream" and content.get("name") == "stderr":
        parts = [p.strip() for p in re.split(r"[\r\n]", content.get("text", "")) if p.strip()]
        line = parts[-1] if parts else ""
        match = _TQDM_STATS.search(line)
        if match:
            head = line[: match.start()].split("|")[0].strip()
            return f"{head} {match.group(1)}".strip()[:70], previous
        return None, previous
    if kind in ("display_data", "update_display_data"):  # transformers' Trainer in a kernel: an HTML <progress> bar
        page = content.get("data", {}).get("text/html", "")
        if isinstance(page, list):
            page = "".join(page)
        if "<progress" not in page:
            return None, previous
        text = " ".join(html.unescape(re.sub(r"</?[A-Za-z][^>]*>", " ", page.split("<table")[0])).split())
        match = re.search(r"\[\s*\d+/\d+[^\]]*\]", text)
        if match:
            return f"{text[: match.start()].strip()} {match.group(0)}".strip()[:70], previous
        return None, previous
    if kind in ("comm_msg", "comm_open"):
        value = content.get("data", {}).get("state", {}).get("value")
        if not isinstance(value, str):
            return None, previous
        value = html.unescape(re.sub(r"</?[A-Za-z][^>]*>", "", value)).replace("\u2007", " ").strip()
        match = _TQDM_STATS.search(value)
        if match:
            return f"{previous.split('|')[0].strip()} {match.group(1)}".strip()[:70], previous
        return None, value
    return None, previous


def _with_inner_progress(base, report):
    """``base`` (an nbclient executor) that passes what progress bars inside cells say to ``report``."""

    class Executor(base):
        _inner_previous = ""

        def process_message(self, msg, cell, cell_index):
            line, self._inner_previous = inner_progress_text(msg, self._inner_previous)
            if line:
                report(line)
            return super().process_message(msg, cell, cell_index)

    return Executor


def execute_notebook(path: str | os.PathLike, preset: str = "quick", figures_dir: str | os.PathLike | None = None, timeout: int | None = 1800,
                     runs_dir: str | os.PathLike | None = None, progress: bool = False, out_dir: str | os.PathLike | None = None):
    """Execute a notebook top to bottom in its own folder and return the executed ``nbformat`` node.

    The preset reaches the notebook's CONFIG cell through ``$VLM2VLA_PRESET``; figures go to
    ``figures_dir`` through ``$VLM2VLA_FIGURES_DIR`` and run outputs to ``runs_dir`` through
    ``$VLM2VLA_RUNS_DIR`` when given. ``timeout``: seconds per cell (None: no limit).
    ``progress``: a bar over the code cells, with the section being run and what a
    progress bar inside the running cell says (``inner_progress_text``). ``out_dir``: where the
    executed notebook is written (as ``make figures`` keeps them in ``build/notebooks``). Raises
    ``nbclient.exceptions.CellExecutionError`` (with the failing cell's traceback) on failure.
    """
    import nbformat
    from nbconvert.preprocessors import ExecutePreprocessor  # nbconvert --execute, with its hooks

    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    saved = {k: os.environ.get(k) for k in ("VLM2VLA_PRESET", "VLM2VLA_FIGURES_DIR", "VLM2VLA_RUNS_DIR")}
    os.environ["VLM2VLA_PRESET"] = preset
    if figures_dir is not None:
        os.environ["VLM2VLA_FIGURES_DIR"] = str(figures_dir)
    if runs_dir is not None:
        os.environ["VLM2VLA_RUNS_DIR"] = str(runs_dir)
    hooks, bar, preprocessor = {}, None, ExecutePreprocessor
    if progress:
        from tqdm.auto import tqdm

        code_cells = [c for c in nb.cells if c.cell_type == "code"]
        bar = tqdm(total=len(code_cells), desc=path.stem, unit="cell")
        section = {"title": ""}

        def started(cell, cell_index, **_):
            for c in nb.cells[: cell_index + 1]:  # the last heading above this cell
                if c.cell_type == "markdown" and c.source.lstrip().startswith("#"):
                    section["title"] = c.source.lstrip().splitlines()[0].lstrip("# ")[:40]
            bar.set_postfix_str(section["title"])

        def inner(text: str):  # a progress bar inside the cell (a training run, an evaluation): shown beside the section
            bar.set_postfix_str(f"{section['title']} · {text}" if text else section["title"])

        preprocessor = _with_inner_progress(ExecutePreprocessor, inner)

        def executed(cell, cell_index, **_):
            if cell.cell_type == "code":
                bar.update(1)

        hooks = {"on_cell_start": started, "on_cell_executed": executed}
    try:
        preprocessor(timeout=timeout, kernel_name="python3", **hooks).preprocess(nb, {"metadata": {"path": str(path.parent)}})
    finally:
        if bar is not None:
            bar.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, str(Path(out_dir) / path.name))
    return nb


def figures_dir_for(preset: str, root: str | os.PathLike = ".") -> Path:
    """Where ``make figures`` writes a preset's figures: ``figures/`` for ``teach`` (the gallery and the
    cached episodes), ``build/figures-<preset>`` for the others, so a quick pass never overwrites them."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    return Path(root) / ("figures" if preset == "teach" else f"build/figures-{preset}")


def preset() -> str:
    """The preset a notebook should run: ``$VLM2VLA_PRESET`` or 'teach'."""
    value = os.environ.get("VLM2VLA_PRESET", "teach")
    if value not in PRESETS:
        raise ValueError(f"VLM2VLA_PRESET must be one of {PRESETS}, got {value!r}")
    return value


def check_preset(value) -> str:
    """``value`` if it names a preset (a notebook's PRESET, also when papermill's ``-p PRESET`` set it)."""
    if value not in PRESETS:
        raise ValueError(f"PRESET must be one of {PRESETS}, got {value!r}")
    return value
