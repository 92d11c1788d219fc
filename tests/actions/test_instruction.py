import numpy as np
import pytest

from handvla.actions.instruction import (
    IDLE,
    captions_at,
    finish_caption,
    is_idle,
    main_hand_caption,
    make_instruction,
    parse_instruction,
    sub_hand_caption,
)

CAPTIONS = [("Wipe the table.", (0, 10)), ("Put down the cloth", (10, 20))]
REPHRASE = [
    (["Wipe the table", " Clean the table"], (0, 10)),
    (["Put the cloth down", " Drop the cloth"], (10, 20)),
]


def test_finish_and_form():
    assert finish_caption("  Grasp the spray bottle") == "Grasp the spray bottle."
    assert finish_caption("Done.") == "Done."
    text = make_instruction("None.", "Pick up the cup.")
    assert text == "Left hand: None. Right hand: Pick up the cup."
    assert parse_instruction(text) == ("None.", "Pick up the cup.")
    with pytest.raises(ValueError, match="Left hand"):
        parse_instruction("Left: None. Right: cup")


def test_idle_caption():
    assert is_idle(IDLE) and is_idle(" none ") and is_idle("NONE.")
    assert not is_idle("Pick up the cup.") and not is_idle("None of the cups.")


def test_main_caption_draws_from_first_caption_and_its_rephrasings():
    rng = np.random.default_rng(0)
    seen = {main_hand_caption(CAPTIONS, REPHRASE, rng) for _ in range(200)}
    assert seen == {"Wipe the table.", "Clean the table."}


def test_sub_caption_half_open_ranges():
    assert captions_at(CAPTIONS, 9) == [0]
    assert captions_at(CAPTIONS, 10) == [1]
    assert captions_at(CAPTIONS, 20) == []
    rng = np.random.default_rng(0)
    assert sub_hand_caption(CAPTIONS, REPHRASE, 20, rng) == (IDLE, None)
    caption, rng_range = sub_hand_caption(CAPTIONS, REPHRASE, 12, rng)
    assert rng_range == (10, 20)
    # official quirk: the rephrasings come from the position among the matching captions (0 here)
    assert caption in {"Put down the cloth.", "Wipe the table.", "Clean the table."}


def test_empty_range_never_matches():
    assert captions_at([("Pick up a brush.", (0, 0))], 0) == []


def test_seeded_choices_repeat():
    a = [main_hand_caption(CAPTIONS, REPHRASE, np.random.default_rng(5)) for _ in range(3)]
    assert len(set(a)) == 1
