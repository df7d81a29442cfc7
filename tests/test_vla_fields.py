"""Camera names and the prompt's UTF-8 form, shared by rollout segments and replay rows."""

from __future__ import annotations

import pytest

from structrl.vla_fields import CAMERA_NAME, prompt_text, prompt_utf8


def test_camera_names_are_letters_digits_and_three_marks_up_to_64():
    for name in ("base", "left_wrist", "base.cam-1", "0", "a" * 64):
        assert CAMERA_NAME.fullmatch(name), name
    for name in ("", "_base", ".cam", "a camera", "a/b", "a" * 65, "kamera\u00e9"):
        assert not CAMERA_NAME.fullmatch(name), name


def test_prompt_bytes_round_trip_and_errors_say_where():
    for prompt in ("push the cube", "", "pousser le cub\u00e9 \u2192 \U0001f9ca"):
        assert prompt_text(prompt_utf8(prompt)) == prompt
    with pytest.raises(ValueError, match=r"^not encodable as UTF-8 \(surrogates not allowed at character 5\)$"):
        prompt_utf8("push \ud800")
    with pytest.raises(ValueError, match=r"^not UTF-8 \(invalid start byte at byte 1\)$"):
        prompt_text(b"a\xffb")
