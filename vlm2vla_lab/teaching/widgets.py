"""Interactive notebook parts (ipywidgets), built by functions so they can be tested headless."""

from __future__ import annotations

import io

import numpy as np

#: the widest an explorer's image is drawn (CSS px), so that a laptop screen shows it with its slider and caption
IMAGE_WIDTH = 320


def _png(frame: np.ndarray, scale: int = 4) -> bytes:
    from PIL import Image

    im = Image.fromarray(np.asarray(frame))
    im = im.resize((im.width * scale, im.height * scale), Image.NEAREST)
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return buf.getvalue()


def frame_slider(trajectory, steps=None, scale: int = 4):
    """A slider over a trajectory's frames that shows the frame, its action and the current step.

    Args:
        trajectory: a ``Trajectory``.
        steps: the trajectory's annotated ``Step`` list (with ``start`` set), or None.
    Returns:
        An ``ipywidgets.VBox`` with attributes ``slider``, ``image`` and ``label`` (for tests).
    """
    import ipywidgets as w

    from ..core.actions import format_actions

    n = len(trajectory.images)
    slider = w.IntSlider(value=0, min=0, max=n - 1, step=1, description="t", continuous_update=True)
    image = w.Image(
        format="png",
        value=_png(trajectory.images[0], scale),
        layout=w.Layout(width=f"{IMAGE_WIDTH}px", max_width="100%", flex="0 0 auto"),
    )
    label = w.HTML(layout=w.Layout(margin="0 0 0 12px"))

    def step_at(t: int):
        if not steps:
            return None, None
        for i, s in enumerate(steps):
            if s.start <= t < s.end:
                return i, s
        return len(steps) - 1, steps[-1]  # the final frame belongs to the last step's outcome

    def update(change=None):
        t = slider.value
        image.value = _png(trajectory.images[t], scale)
        i, s = step_at(t)
        action = format_actions([trajectory.actions[t]]) if t < trajectory.num_steps else "(final frame)"
        text = f"<b>t = {t}</b> &nbsp; action: <code>{action}</code>"
        if s is not None:
            text += f"<br>step {i}: <b>{s.step_description}</b> (actions {s.start}-{s.end - 1})<br><i>{s.main_movements}</i>"
        label.value = text

    slider.observe(update, names="value")
    update()
    box = w.VBox([slider, w.HBox([image, label])])  # the caption beside the frame, under the slider
    box.slider, box.image, box.label = slider, image, label
    return box


def chunk_explorer(trajectory, steps=None, cap: float | None = None):
    """Merge-threshold explorer: a slider for the merge cap over one subtask of a trajectory, with
    the raw and merged actions drawn as cumulative paths and counted (App. A.2).

    Args:
        trajectory: a ``Trajectory``.
        steps: its annotated ``Step`` list (default: the rule annotator's); a dropdown picks one.
        cap: the starting cap in metres (default ``actions.MERGE_CAP``).
    Returns:
        An ``ipywidgets.VBox`` with attributes ``cap``, ``subtask``, ``summary`` and ``plot`` (for tests).
    """
    import ipywidgets as w
    import matplotlib.pyplot as plt

    from ..core.actions import MERGE_CAP, format_actions, merge_chunk, merge_spans

    if steps is None:
        from ..data.annotators import RuleAnnotator

        steps = RuleAnnotator().annotate(trajectory)
    if not steps:
        raise ValueError("the trajectory has no annotated steps to explore")
    cap_slider = w.FloatSlider(
        value=cap or MERGE_CAP,
        min=0.005,
        max=0.15,
        step=0.005,
        readout_format=".3f",
        description="cap [m]",
        continuous_update=False,
    )
    subtask = w.Dropdown(
        options=[(f"{i}: {s.step_description}", i) for i, s in enumerate(steps)], value=0, description="subtask"
    )
    summary = w.HTML()
    plot = w.Image(format="png", layout=w.Layout(width=f"{2 * IMAGE_WIDTH}px", max_width="100%"))

    def update(change=None):
        raw = [list(map(float, a)) for a in steps[subtask.value].actions]
        merged = merge_chunk(raw, cap=cap_slider.value)
        summary.value = (
            f"<b>{len(raw)}</b> raw actions -> <b>{len(merged)}</b> merged at cap {cap_slider.value:.3f} m"
            f"<br><code>{format_actions(merged)}</code>"
        )
        fig, ax = plt.subplots(figsize=(6, 2.6))
        ends = [
            end for _, end in merge_spans(raw, cap=cap_slider.value)
        ]  # merged action j ends after raw action end - 1
        raw_path = np.vstack([np.zeros(3), np.cumsum(np.asarray(raw)[:, :3], axis=0)]) * 100
        merged_path = np.vstack([np.zeros(3), np.cumsum(np.asarray(merged)[:, :3], axis=0)]) * 100
        for k, axis in enumerate("xyz"):  # merged action j ends where raw action ends[j] ends
            ax.plot(raw_path[:, k], ".-", color=f"C{k}", alpha=0.35, label=f"raw {axis}")
            ax.plot(np.concatenate([[0], ends]), merged_path[:, k], "o-", color=f"C{k}", label=f"merged {axis}")
        ax.set_xlabel("raw action index")
        ax.set_ylabel("cumulative displacement [cm]")
        ax.set_title(f"{len(raw)} raw -> {len(merged)} merged (cap {cap_slider.value * 100:.1f} cm)", fontsize=9)
        ax.legend(fontsize=7, ncol=3)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        plot.value = buf.getvalue()

    cap_slider.observe(update, names="value")
    subtask.observe(update, names="value")
    update()
    box = w.VBox([w.HBox([subtask, cap_slider]), summary, plot])
    box.cap, box.subtask, box.summary, box.plot = cap_slider, subtask, summary, plot
    return box


def logprob_explorer(model, processor, codec, prompt: str, image=None, chunk: str | None = None):
    """Log-prob explorer: type an action chunk, see its mean log-probability per token as language
    and through ``codec`` (as tokens) under ``model``, teacher-forced after ``prompt`` (Fig. 3). The
    scores follow the text box when it loses focus (Tab, or a click outside it).

    Returns:
        An ``ipywidgets.VBox`` with attributes ``text`` and ``result`` (for tests); ``result.scores``
        holds the last scores ``{representation: logprob_per_token}``.
    """
    import ipywidgets as w

    from ..core.actions import ActionParseError, format_actions, parse_actions
    from ..core.paper_examples import PEPPER_MERGED_TEXT
    from ..models.logprobs import completion_logprobs

    text = w.Textarea(
        value=chunk or PEPPER_MERGED_TEXT,
        layout=w.Layout(width="100%", height="4em"),
        description="chunk",
        continuous_update=False,
    )
    result = w.HTML()
    result.scores = {}
    images = [[image]] if image is not None else None

    def update(change=None):
        try:
            canonical = format_actions(parse_actions(text.value))
        except ActionParseError as exc:
            result.scores = {}
            result.value = f"<span style='color:#b35900'>not an action chunk: {exc}</span>"
            return
        completions = [canonical, codec.encode(canonical)]
        scores = completion_logprobs(model, processor, [prompt, prompt], completions, images * 2 if images else None)
        result.scores = {"language": scores[0]["logprob_per_token"], "tokens": scores[1]["logprob_per_token"]}
        gap = result.scores["language"] - result.scores["tokens"]
        result.value = (
            f"language: <b>{result.scores['language']:.2f}</b> per token ({scores[0]['n_tokens']} tokens)<br>"
            f"tokens ({codec.source or 'codec'}): <b>{result.scores['tokens']:.2f}</b> per token ({scores[1]['n_tokens']} tokens)<br>"
            f"gap: {gap:+.2f} nats per token in favour of {'language' if gap > 0 else 'tokens'}"
        )

    text.observe(update, names="value")
    update()
    box = w.VBox([text, result])
    box.text, box.result = text, result
    return box


def rollout_player(row, scale: int = 4):
    """Step through a recorded episode (``closed_loop.run_episode(..., record=True)``): the frame, and
    the subtask, motion plan and action the policy was executing at that frame.

    Returns:
        An ``ipywidgets.VBox`` with attributes ``slider``, ``image`` and ``label`` (for tests).
    """
    import html

    import ipywidgets as w

    frames, overlays = row.get("frames"), row.get("overlays")
    if not frames:
        raise ValueError("the episode has no frames: run it with record=True")
    slider = w.IntSlider(value=0, min=0, max=len(frames) - 1, description="frame", continuous_update=True)
    play = w.Play(value=0, min=0, max=len(frames) - 1, interval=250)
    w.jslink((play, "value"), (slider, "value"))
    image = w.Image(
        format="png",
        value=_png(frames[0], scale),
        layout=w.Layout(width=f"{IMAGE_WIDTH}px", max_width="100%", flex="0 0 auto"),
    )
    label = w.HTML(layout=w.Layout(margin="0 0 0 12px"))
    head = f"<b>{html.escape(str(row.get('policy', '')))}</b> on {html.escape(str(row.get('task', '')))}: score {row.get('score')}"

    def update(change=None):
        t = slider.value
        image.value = _png(frames[t], scale)
        subtask, plan, action = overlays[t] if overlays and t < len(overlays) else ("", "", "")
        label.value = (
            f"{head}<br>frame {t} / {len(frames) - 1}<br>subtask: <b>{html.escape(str(subtask))}</b><br>"
            f"plan: <i>{html.escape(str(plan))}</i><br>action: <code>{html.escape(str(action))}</code>"
        )

    slider.observe(update, names="value")
    update()
    box = w.VBox([w.HBox([play, slider]), w.HBox([image, label])])
    box.slider, box.image, box.label = slider, image, label
    return box
