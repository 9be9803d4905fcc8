"""An lmms-eval model for anything ``loader.load`` accepts, registered as ``vlm2vla_lab``.

Registration is through the entry-point group ``lmms_eval.models`` (see ``pyproject.toml``), so
after ``pip install -e .``::

    python -m lmms_eval --model vlm2vla_lab --model_args pretrained=micro --tasks minibench \\
        --include_path "$(python -c 'import vlm2vla_lab.evaluation.vqa as v; print(v.lmms_task_dir())')"

or, on a GPU with a real checkpoint and a LoRA adapter, the paper's suite::

    python -m lmms_eval --model vlm2vla_lab --model_args pretrained=google/gemma-3-12b-it,adapter=runs/lora \\
        --tasks mmmu_val,mmstar,ai2d,realworldqa --batch_size 8

The class relies on lmms-eval's request arguments alone (``context, gen_kwargs, doc_to_visual,
doc_id, task, split``), so it works with any ``generate_until`` task, not only MiniBench.
"""

from __future__ import annotations

from lmms_eval.api.model import lmms

from ..models.loader import encode, generate, load


def manifest():
    """The entry-point payload: ``ModelManifest`` naming our simple model class."""
    from lmms_eval.models.registry_v2 import ModelManifest

    return ModelManifest(model_id="vlm2vla_lab", simple_class_path="vlm2vla_lab.evaluation.lmms_plugin.VLM2VLALab")


class VLM2VLALab(lmms):
    """lmms-eval wrapper. Model args: ``pretrained`` (a name, folder or hub id), ``adapter``,
    ``device``, ``batch_size``. ``model=`` and ``processor=`` objects may be passed directly."""

    is_simple = True

    def __init__(
        self,
        pretrained: str = "micro",
        adapter: str | None = None,
        device: str = "cpu",
        batch_size: int | str = 1,
        model=None,
        processor=None,
        **kwargs,
    ):
        super().__init__()
        if model is None:
            model, processor = load(pretrained, adapter=adapter, device=device)
        self.model, self.processor = model, processor
        self.batch_size_per_gpu = int(batch_size)
        self._rank, self._world_size = 0, 1

    @property
    def batch_size(self):
        return self.batch_size_per_gpu

    @property
    def rank(self):
        return self._rank

    @property
    def world_size(self):
        return self._world_size

    def _visuals(self, doc_to_visual, doc_id, task, split):
        visuals = doc_to_visual(self.task_dict[task][split][doc_id]) if doc_to_visual is not None else []
        return [v for v in (visuals or []) if hasattr(v, "convert")]

    def _generate_one(self, context, gen_kwargs, visuals):
        gen_kwargs = dict(gen_kwargs or {})
        text = generate(
            self.model,
            self.processor,
            [context],
            [visuals] if visuals else None,
            max_new_tokens=int(gen_kwargs.get("max_new_tokens", 32)),
            temperature=float(gen_kwargs.get("temperature", 0) or 0),
            top_p=float(gen_kwargs.get("top_p", 1.0) or 1.0),
        )[0]
        until = gen_kwargs.get("until") or []
        for stop in [until] if isinstance(until, str) else until:
            if stop and stop in text:
                text = text.split(stop)[0]
        return text

    def generate_until(self, requests):
        from tqdm.auto import tqdm

        out = []
        for req in tqdm(requests, desc="vlm2vla_lab generating", disable=len(requests) < 50):
            context, gen_kwargs, doc_to_visual, doc_id, task, split = req.args
            out.append(self._generate_one(context, gen_kwargs, self._visuals(doc_to_visual, doc_id, task, split)))
        return out

    def generate_until_multi_round(self, requests):
        """Rounds follow lmms-eval's protocol: after round 0, ``doc_to_text(doc, previous_output=...,
        round_idx=k, previous_round_info=...)`` returns (visuals, context, terminal, round_results, info)."""
        out = []
        for req in requests:
            context, gen_kwargs, doc_to_visual, doc_to_text, doc_id, task, split = req.args
            doc = self.task_dict[task][split][doc_id]
            visuals, outputs, info, k, result = self._visuals(doc_to_visual, doc_id, task, split), [], None, 0, None
            while True:
                if k:
                    visuals, context, terminal, result, info = doc_to_text(
                        doc, previous_output=outputs, round_idx=k, previous_round_info=info
                    )
                    visuals = [v for v in (visuals or []) if hasattr(v, "convert")]
                    if terminal:
                        break
                outputs.append(self._generate_one(context, gen_kwargs, visuals))
                k += 1
            out.append(result if result is not None else outputs)
        return out

    def loglikelihood(self, requests):
        """(sum log p(continuation | context), whether greedy decoding would produce it), teacher forced."""
        import torch

        from ..models.loader import chat_prompt

        res = []
        for req in requests:
            context, continuation, doc_to_visual, doc_id, task, split = req.args
            if callable(continuation):  # lmms-eval passes doc_to_target for multiple choice
                continuation = continuation(self.task_dict[task][split][doc_id])
            visuals = self._visuals(doc_to_visual, doc_id, task, split)
            prompt = chat_prompt(self.processor, context, len(visuals))
            inputs = encode(self.processor, [prompt + continuation], [visuals] if visuals else None)
            n_prompt = encode(self.processor, [prompt], [visuals] if visuals else None)["input_ids"].shape[1]
            with torch.no_grad():
                logits = self.model(**inputs).logits[0, :-1].float()
            target = inputs["input_ids"][0, 1:]
            logp = torch.log_softmax(logits, -1)
            span = slice(n_prompt - 1, None)
            res.append(
                (
                    float(logp[span].gather(1, target[span, None]).sum()),
                    bool((logits[span].argmax(-1) == target[span]).all()),
                )
            )
        return res
