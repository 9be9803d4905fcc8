import math
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlm2vla_lab.core.actions import (
    ActionParseError,
    TokenActionCodec,
    describe_motion,
    direction_label,
    format_actions,
    merge_chunk,
    merge_spans,
    parse_actions,
)
from vlm2vla_lab.core.paper_examples import PEPPER_MERGED_TEXT, PEPPER_RAW, PEPPER_TOKEN_TEXT

# --- the paper's examples, digit for digit ---------------------------------------------------


def test_pepper_example_merges_to_the_papers_four_actions():
    merged = merge_chunk(PEPPER_RAW)
    assert len(merged) == 4
    assert format_actions(merged) == PEPPER_MERGED_TEXT
    assert merge_spans(PEPPER_RAW) == [(0, 3), (3, 8), (8, 9), (9, 10)]


def test_pepper_example_encodes_to_the_papers_token_string():
    codec = TokenActionCodec.gemma3()
    assert codec.encode(PEPPER_MERGED_TEXT) == PEPPER_TOKEN_TEXT
    assert codec.decode(PEPPER_TOKEN_TEXT) == PEPPER_MERGED_TEXT


def test_gemma3_table_matches_app_a3():
    codec = TokenActionCodec.gemma3()
    assert codec.tokens[0] == "<unused6133>" and codec.tokens[9] == "<unused6142>"
    assert codec.token_ids == tuple(range(262035, 262045))


# --- format ---------------------------------------------------------------------------------


def test_format_rounds_to_three_decimals_and_never_writes_negative_zero():
    assert format_actions([[-0.0004, 0.00049, -0.0, 1]]) == "[[0.0, 0.0, 0.0, 1.0]]"
    assert format_actions([[0.0124, -0.0126, 0.1, 0]]) == "[[0.012, -0.013, 0.1, 0.0]]"


def test_format_accepts_numpy():
    import numpy as np

    assert format_actions(np.array([[0.001, 0.002, 0.003, 1.0]])) == "[[0.001, 0.002, 0.003, 1.0]]"


@pytest.mark.parametrize("bad", [[[0.0, 0.0, 1.0]], [[0.0, 0.0, 0.0, float("nan")]], [["a", 0, 0, 1]], "[[0,0,0,1]]"])
def test_format_rejects_malformed_chunks(bad):
    with pytest.raises(ValueError):
        format_actions(bad)


# --- parse ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("[[0.1, -0.02, 0.0, 1.0]]", [[0.1, -0.02, 0.0, 1.0]]),
        ("  [[0,0,0,1],\n [0, 0, -0.05, 0]]  ", [[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, -0.05, 0.0]]),
        ("```python\n[[0.001, 0.0, 0.0, 1]]\n```", [[0.001, 0.0, 0.0, 1.0]]),
        ("```\n[[0.001, 0.0, 0.0, 1]]\n```", [[0.001, 0.0, 0.0, 1.0]]),
        ("Actions: [[0.05, 0.05, 0.05, 0]]", [[0.05, 0.05, 0.05, 0.0]]),
        ("Action chunk:\n```json\n[[0.05, 0.05, 0.05, 0]]\n```", [[0.05, 0.05, 0.05, 0.0]]),
        ("```[[0.01, 0.0, 0.0, 1.0]]```", [[0.01, 0.0, 0.0, 1.0]]),
        ("[[-0.0, 1e-3, +0.002, 1.000]]", [[0.0, 0.001, 0.002, 1.0]]),
        ("[[0.1, 0.1, 0.1, 1.0],]", [[0.1, 0.1, 0.1, 1.0]]),
        ("[[ -0.002 , -0.004 , -0.023 , 1.0 ]]", [[-0.002, -0.004, -0.023, 1.0]]),
    ],
)
def test_parse_is_tolerant(text, expected):
    assert parse_actions(text) == expected


MALFORMED = [
    ("", "no action chunk"),
    ("   ", "no action chunk"),
    ("move left a bit", "must start with '['"),
    ("[[0.1, 0.2, 0.3]]", "row 0 has 3 values"),
    ("[[0.1, 0.2, 0.3, 1.0], [0.1, 0.2, 0.3, 1.0, 5]]", "row 1 has 5 values"),
    ("[0.1, 0.2, 0.3, 1.0]", "one flat list of numbers"),
    ("[]", "empty"),
    ("[[0.1, 'up', 0.3, 1.0]]", "row 0 value 1 is 'up'"),
    ("[[0.1, 0.2, 0.3, True]]", "row 0 value 3 is True"),
    ("[[0.1, 0.2, 0.3, 1.0]", "not a Python list of lists"),
    ("[[0.01, 0.02, 0.03, 1e999]]", "must be finite"),
    ("[[0.01, 0.02, nan, 1.0]]", "row 0 value 2 is nan, not a number"),
    ("[(0.1, 0.2, 0.3, 1.0)]", "row 0 starts with (0.1, not a list"),
    ("[[0.1, 0.2, x, 1.0]]", "row 0 value 2 is x, not a number"),
    ("[[0.1, 0.2, 0.3, 1.0]] and then [[1, 2, 3, 4]]", "not a Python list of lists"),
    ("[[[0.1, 0.2, 0.3, 1.0]]]", "row 0 holds a list"),
    ("{'dx': 0.1}", "must start with '['"),
    ("[[0.1, 0.2, 0.3, None]]", "row 0 value 3 is None"),
]


@pytest.mark.parametrize("text, message", MALFORMED)
def test_parse_rejects_malformed_text_with_a_specific_error(text, message):
    with pytest.raises(ActionParseError) as err:
        parse_actions(text)
    assert message in str(err.value)
    if text.strip():
        assert repr(text[:20])[1:-1][:10] in str(err.value)  # the offending text is quoted


def test_parse_error_is_a_value_error():
    assert issubclass(ActionParseError, ValueError)


# --- merge ----------------------------------------------------------------------------------


def test_merge_closes_on_gripper_change_sign_flip_and_cap():
    assert merge_chunk([[0.01, 0, 0, 1], [0.01, 0, 0, 0]]) == [[0.01, 0, 0, 1], [0.01, 0, 0, 0]]
    assert merge_chunk([[0.01, 0, 0, 1], [-0.01, 0, 0, 1]]) == [[0.01, 0, 0, 1], [-0.01, 0, 0, 1]]
    assert merge_chunk([[0.03, 0, 0, 1], [0.03, 0, 0, 1]]) == [[0.03, 0, 0, 1], [0.03, 0, 0, 1]]
    # exactly at the cap is allowed ('exceed' is strict), despite float noise in the sum
    assert merge_chunk([[0.045, 0, 0, 1], [0.005, 0, 0, 1]]) == [[0.05, 0, 0, 1]]
    # a zero component never counts as a sign flip
    assert merge_chunk([[0.0, 0.01, 0, 1], [0.01, -0.0, 0, 1]]) == [[0.01, 0.01, 0, 1]]


def test_merge_cap_is_a_parameter():
    raw = [[0.01, 0, 0, 1]] * 10
    assert len(merge_chunk(raw, cap=0.05)) == 2
    assert len(merge_chunk(raw, cap=0.02)) == 5
    assert len(merge_chunk(raw, cap=1.0)) == 1


value = st.floats(-0.03, 0.03, allow_nan=False).map(lambda v: round(v, 3))
row = st.tuples(value, value, value, st.sampled_from([0.0, 1.0])).map(list)


@settings(max_examples=200, deadline=None)
@given(st.lists(row, min_size=1, max_size=40))
def test_merge_preserves_displacement_between_gripper_changes(rows):
    merged = merge_chunk(rows)
    cap = 0.05

    def segments(rs):
        out, cur = [], None
        for r in rs:
            if cur is None or r[3] != cur[3]:
                cur = [0.0, 0.0, 0.0, r[3]]
                out.append(cur)
            for k in range(3):
                cur[k] += r[k]
        return out

    for a, b in zip(segments(rows), segments(merged), strict=True):
        assert a[3] == b[3]
        assert all(math.isclose(a[k], b[k], abs_tol=1e-6) for k in range(3))
    for m, (s, e) in zip(merged, merge_spans(rows)):
        assert all(abs(m[k]) <= cap + 1e-9 or e - s == 1 for k in range(3))
    assert len(merged) <= len(rows)


@settings(max_examples=200, deadline=None)
@given(st.lists(row, min_size=1, max_size=20))
def test_format_parse_round_trip(rows):
    text = format_actions(rows)
    parsed = parse_actions(text)
    assert format_actions(parsed) == text
    assert all(math.isclose(p, r, abs_tol=5e-4) for pr, rr in zip(parsed, rows) for p, r in zip(pr, rr))
    assert "-0.0," not in text and "-0.0]" not in text


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="0123456789[]-., \nabcXYZ<>", max_size=80))
def test_token_codec_round_trip(text):
    codec = TokenActionCodec.gemma3()
    encoded = codec.encode(text)
    assert codec.decode(encoded) == text
    assert not any(c.isdigit() for c in re.sub(r"<unused\d+>", "", encoded))  # every digit became a token


@settings(max_examples=100, deadline=None)
@given(st.lists(row, min_size=1, max_size=10))
def test_token_codec_round_trip_on_chunks_from_least_likely_tokens(rows):
    codec = TokenActionCodec.from_least_likely(["ĠXq", "Ġzz", "ß", "¤", "Ø", "ŀ", "ŋ", "ƕ", "ǂ", "ɤ"])
    text = format_actions(rows)
    enc = codec.encode(text)
    assert not any(c.isdigit() for c in enc)
    assert codec.decode(enc) == text
    assert TokenActionCodec.from_json(codec.to_json()) == codec


@pytest.mark.parametrize(
    "tokens, message",
    [
        (["a"] * 10, "distinct"),
        ([f"t{i}" for i in range(9)], "exactly 10"),
        (["<u1>", "<u1>x", "b", "c", "d", "e", "f", "g", "h", "i"], "part of"),
        (["", "b", "c", "d", "e", "f", "g", "h", "i", "j"], "non-empty"),
        (["[", "b", "c", "d", "e", "f", "g", "h", "i", "j"], "collides"),
    ],
)
def test_codec_rejects_ambiguous_tables(tokens, message):
    with pytest.raises(ValueError, match=message):
        TokenActionCodec.from_least_likely(tokens)


def test_codec_refuses_text_that_already_holds_a_token():
    with pytest.raises(ValueError, match="already contains"):
        TokenActionCodec.gemma3().encode("<unused6133>")


# --- direction words ------------------------------------------------------------------------


def test_direction_label_uses_the_25mm_threshold():
    chunk = [[0.02, -0.03, 0.0, 1], [0.01, 0.0, -0.024, 1]]
    assert direction_label(chunk, "x") == "forward"  # 3 cm
    assert direction_label(chunk, "y") == "right"  # -3 cm
    assert direction_label(chunk, "z") == "none"  # -2.4 cm
    assert direction_label(chunk, 2, threshold=0.02) == "down"
    assert direction_label([[-0.03, 0, 0.03, 1]], "dx") == "backward"
    assert direction_label([[-0.03, 0.03, 0.03, 1]], "y") == "left"
    assert direction_label([[-0.03, 0, 0.03, 1]], "z") == "up"
    with pytest.raises(ValueError, match="axis"):
        direction_label(chunk, "w")


def test_describe_motion_phrases():
    assert (
        describe_motion([[0.0, -0.01, -0.03, 1.0]])
        == "Primarily downward (-dz) and slightly right (-dy). Gripper remains open (1)."
    )
    assert (
        describe_motion([[-0.03, -0.03, -0.03, 1.0]])
        == "Primarily backward (-dx), right (-dy), and downward (-dz). Gripper remains open (1)."
    )
    assert (
        describe_motion([[0.002, -0.007, -0.010, 0.0]], previous_gripper=1.0)
        == "Slightly right (-dy) and down (-dz). Close gripper (0). Gripper changes to 0."
    )
    assert (
        describe_motion([[0.0, 0.0, 0.001, 1.0]], previous_gripper=0.0)
        == "No significant translation. Open gripper (1). Gripper changes to 1."
    )
    assert describe_motion([[0.0, 0.0, 0.05, 0.0]]) == "Primarily upward (+dz). Gripper remains closed (0)."


def test_docstring_examples():
    import doctest

    import vlm2vla_lab.core.actions as module

    result = doctest.testmod(module)
    assert result.attempted >= 2 and result.failed == 0


def test_one_list_of_representations_and_one_error_for_another():
    """The representations are named once (core.actions) and every layer refuses another the same way."""
    from vlm2vla_lab.core.actions import REPRESENTATIONS, check_representation
    from vlm2vla_lab.core.errors import UnknownName
    from vlm2vla_lab.data.sft import build_examples
    from vlm2vla_lab.training import config

    assert config.REPRESENTATIONS is REPRESENTATIONS == ("language", "tokens")
    assert check_representation("tokens") == "tokens"
    with pytest.raises(UnknownName, match="representation must be one of"):
        check_representation("bits")
    with pytest.raises(UnknownName, match="representation must be one of"):
        build_examples([], representation="bits")
