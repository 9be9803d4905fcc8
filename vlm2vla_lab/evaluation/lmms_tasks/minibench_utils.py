"""lmms-eval task helpers for MiniBench (copied next to the generated task YAMLs)."""

from vlm2vla_lab.models.world import answer_correct


def doc_to_visual(doc):
    return [doc["image"].convert("RGB")]


def doc_to_text(doc, lmms_eval_specific_kwargs=None):
    return doc["question"]


def process_results(doc, results):
    # the metric keeps its name; pointing answers are scored by distance (world.answer_correct)
    pred = results[0] if results else ""
    return {"exact_match": float(answer_correct(pred, doc["answer"], doc.get("category")))}


def _category(name):
    def process(dataset):
        return dataset.filter(lambda c: c == name, input_columns="category")

    return process


process_perception = _category("perception")
process_counting = _category("counting")
process_spatial = _category("spatial")
process_pictures = _category("pictures")
process_reading = _category("reading")
process_multilingual = _category("multilingual")
process_text = _category("text")
process_pointing = _category("pointing")
