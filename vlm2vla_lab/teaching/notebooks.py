"""Executing the numbered notebooks (what ``make figures`` and the test suite do)."""

from __future__ import annotations

import html
import os
import re
from pathlib import Path

from ..core.errors import UnknownName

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


def execute_notebook(
    path: str | os.PathLike,
    preset: str = "quick",
    figures_dir: str | os.PathLike | None = None,
    timeout: int | None = 1800,
    runs_dir: str | os.PathLike | None = None,
    progress: bool = False,
    out_dir: str | os.PathLike | None = None,
):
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
        raise UnknownName(f"preset must be one of {PRESETS}, got {preset!r}")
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

        def inner(
            text: str,
        ):  # a progress bar inside the cell (a training run, an evaluation): shown beside the section
            bar.set_postfix_str(f"{section['title']} · {text}" if text else section["title"])

        preprocessor = _with_inner_progress(ExecutePreprocessor, inner)

        def executed(cell, cell_index, **_):
            if cell.cell_type == "code":
                bar.update(1)

        hooks = {"on_cell_start": started, "on_cell_executed": executed}
    try:
        preprocessor(timeout=timeout, kernel_name="python3", **hooks).preprocess(
            nb, {"metadata": {"path": str(path.parent)}}
        )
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
        raise UnknownName(f"preset must be one of {PRESETS}, got {preset!r}")
    return Path(root) / ("figures" if preset == "teach" else f"build/figures-{preset}")


def repo_root(start: str | os.PathLike | None = None) -> Path:
    """The repository a notebook runs in, found from the working folder ``start`` (default: the
    current one): the first of it and its parents that holds ``notebooks/`` and ``data_samples/``
    (what the notebooks read). So a notebook's paths hold whether it runs from ``notebooks/``
    (Jupyter, ``make figures``) or from the repository root (``papermill notebooks/00_....ipynb
    out.ipynb``), and in a copy of those two folders."""
    here = Path(start if start is not None else os.getcwd()).absolute()
    for folder in (here, *here.parents):
        if (folder / "notebooks").is_dir() and (folder / "data_samples").is_dir():
            return folder
    raise FileNotFoundError(
        f"{here} is not inside a vlm2vla-lab checkout (no folder above it holds notebooks/ and data_samples/)"
    )


def preset() -> str:
    """The preset a notebook should run: ``$VLM2VLA_PRESET`` or 'teach'."""
    value = os.environ.get("VLM2VLA_PRESET", "teach")
    if value not in PRESETS:
        raise UnknownName(f"VLM2VLA_PRESET must be one of {PRESETS}, got {value!r}")
    return value


def check_preset(value) -> str:
    """``value`` if it names a preset (a notebook's PRESET, also when papermill's ``-p PRESET`` set it)."""
    if value not in PRESETS:
        raise UnknownName(f"PRESET must be one of {PRESETS}, got {value!r}")
    return value


# --- the browsable results page (make figures) --------------------------------------------------------


def figure_snapshot(figures_dir: str | os.PathLike) -> dict[str, float]:
    """``relative path -> mtime`` of every file under a figures folder (to see what a notebook wrote)."""
    root = Path(figures_dir)
    return (
        {str(p.relative_to(root)): p.stat().st_mtime for p in root.rglob("*") if p.is_file()} if root.exists() else {}
    )


def written_since(before: dict[str, float], figures_dir: str | os.PathLike) -> list[str]:
    """The files of ``figures_dir`` that are new or rewritten since ``before`` (``figure_snapshot``)."""
    now = figure_snapshot(figures_dir)
    return sorted(p for p, t in now.items() if before.get(p) != t)


def _title(nb) -> str:
    for cell in nb.cells:
        if cell.cell_type == "markdown" and cell.source.lstrip().startswith("# "):
            return cell.source.lstrip().splitlines()[0][2:].strip()
    return ""


def _table_html(path: Path, max_rows: int = 12) -> str:
    import pandas as pd

    try:
        df = pd.read_csv(path)
    except Exception as exc:  # noqa: BLE001 - a table that does not parse is linked, not shown
        return f"<p>(not shown: {html.escape(type(exc).__name__)})</p>"
    more = f"<p>{len(df) - max_rows} more rows in the file.</p>" if len(df) > max_rows else ""
    return df.head(max_rows).to_html(index=False, float_format=lambda v: f"{v:.3g}", border=0, classes="table") + more


def build_site(
    executed: list[tuple[str | os.PathLike, list[str]]],
    figures_dir: str | os.PathLike,
    site_dir: str | os.PathLike,
    preset: str = "teach",
) -> Path:
    """Write ``site_dir/index.html``: for each executed notebook, in reading order, a link to it as HTML
    (``site_dir/notebooks/<name>.html``), the figures it wrote and its tables (the data files beside
    them, the first rows shown). ``executed``: (executed notebook path, files it wrote under
    ``figures_dir``, as ``written_since`` gives them). The figures are copied into ``site_dir/figures``
    so the page stands alone. Returns the index path."""
    import shutil

    import nbformat
    from nbconvert import HTMLExporter

    site, figures = Path(site_dir), Path(figures_dir)
    (site / "notebooks").mkdir(parents=True, exist_ok=True)
    exporter = HTMLExporter(template_name="lab")
    sections = []
    for path, written in executed:
        path = Path(path)
        nb = nbformat.read(path, as_version=4)
        body, _ = exporter.from_notebook_node(nb)
        (site / "notebooks" / f"{path.stem}.html").write_text(body, encoding="utf-8")
        parts = [
            f"<h2 id='{path.stem}'>{html.escape(_title(nb) or path.stem)}</h2>",
            f"<p><a href='notebooks/{path.stem}.html'>the executed notebook</a> ({html.escape(path.name)})</p>",
        ]
        for rel in written:
            src = figures / rel
            (site / "figures" / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, site / "figures" / rel)
        for rel in (r for r in written if r.endswith((".png", ".gif"))):
            parts.append(
                f"<figure><a href='figures/{rel}'><img src='figures/{rel}' alt='{html.escape(rel)}'></a>"
                f"<figcaption>{html.escape(rel)}</figcaption></figure>"
            )
        for rel in (r for r in written if r.endswith(".csv")):
            parts.append(
                f"<details><summary>table <a href='figures/{rel}'>{html.escape(rel)}</a></summary>{_table_html(figures / rel)}</details>"
            )
        for rel in (r for r in written if r.endswith((".json", ".jsonl"))):
            parts.append(f"<p>data <a href='figures/{rel}'>{html.escape(rel)}</a></p>")
        sections.append("\n".join(parts))
    toc = "".join(f"<li><a href='#{Path(p).stem}'>{html.escape(Path(p).stem)}</a></li>" for p, _ in executed)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>vlm2vla-lab: figures and notebooks ({html.escape(preset)})</title>
<style>body {{font-family: sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em}}
figure {{display: inline-block; margin: 0.5em; vertical-align: top}} figure img {{max-width: 500px; max-height: 320px}}
figcaption {{font-size: 0.8em; color: #555}} table {{border-collapse: collapse; font-size: 0.8em}}
td, th {{padding: 2px 6px; border-bottom: 1px solid #ddd}}</style></head>
<body><h1>vlm2vla-lab: figures, tables and notebooks</h1>
<p>Written by <code>make figures</code> (preset <code>{html.escape(preset)}</code>): every notebook executed, in reading order,
with the figures and tables it wrote. Each figure links to its full size; each table to its data file.</p>
<ol>{toc}</ol>
{"".join(f"<section>{s}</section>" for s in sections)}
</body></html>
"""
    index = site / "index.html"
    index.write_text(page, encoding="utf-8")
    return index
