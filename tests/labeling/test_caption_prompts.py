import json

import pytest

from handvla.labeling.caption.prompts import (
    MAX_CAPTION_CHARS,
    CaptionTooLongError,
    parse_instruction,
    parse_rephrasings,
)


def test_instructions_over_the_length_limit_are_refused():
    assert parse_instruction("x" * MAX_CAPTION_CHARS) == "x" * MAX_CAPTION_CHARS
    with pytest.raises(CaptionTooLongError, match=f"instruction of {MAX_CAPTION_CHARS + 1} characters"):
        parse_instruction("x" * (MAX_CAPTION_CHARS + 1) + "\nsecond line")
    assert parse_instruction("N/A") is None


def test_rephrasings_over_the_length_limit_are_refused():
    with pytest.raises(CaptionTooLongError, match="rephrasing of"):
        parse_rephrasings(json.dumps(["Open the lid.", "y" * (MAX_CAPTION_CHARS + 1)]))
    many = ["Open the lid.", "Lift the lid.", "y" * (MAX_CAPTION_CHARS + 1)]
    assert parse_rephrasings(json.dumps(many), count=2) == many[:2]  # only the kept ones count
